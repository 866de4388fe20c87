"""Scenario files (docs/conventions.md section 4): machine, initial pose, terrain and inputs."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._files import read_toml, resolve
from ._validate import Table
from .constants import (
    MAX_FORWARD_SPEED,
    MAX_JOINT_RATE_DEG_S,
    MAX_POSITION,
    MAX_SPROCKET_RATE,
)
from .errors import InputError
from .machine import Machine, load_machine
from .soil import RIGID, Soil, soil_from_terrain_table
from .terrain import Terrain, terrain_from_table

__all__ = [
    "FORWARD_MODELS",
    "ForwardModel",
    "InputProfile",
    "Scenario",
    "load_scenario",
    "scenario_from_dict",
]

MAX_STEPS = 20_000_000
"""Largest number of output steps a scenario may ask for."""

_TOP_KEYS = frozenset(
    {"name", "description", "machine", "duration", "dt", "initial", "terrain", "inputs",
     "contact", "model", "control"}
)
_MODEL_KEYS = frozenset({"forward", "slip_ratio", "lateral_ratio"})
MAX_YAW_RATE_DEG_S = 30.0
"""Largest yaw rate an input profile may ask for, deg/s."""

_INITIAL_KEYS = frozenset({"alpha_deg", "rpy_deg", "position", "outrigger", "settle"})
_CONTACT_KEYS = frozenset({"correction"})
_CORRECTIONS = ("pose_and_legs", "pose", "none")
_INPUT_KEYS = frozenset(
    {"time", "alpha_rate_deg_s", "sprocket_rate", "sprocket", "forward_speed", "yaw_rate_deg_s"}
)


FORWARD_MODELS = ("least-squares", "load-weighted", "slip")
"""Names of the forward models (scenario ``[model] forward``; the solutions are in
:mod:`quadcrawler.slip`)."""


@dataclass(frozen=True)
class ForwardModel:
    """Which forward solution the simulator uses, with its parameters (``[model]``).

    A description (what the scenario file asks for); the solutions themselves are
    :func:`quadcrawler.slip.forward_twist_model`.

    Attributes
    ----------
    kind : str
        One of :data:`FORWARD_MODELS`.
    slip_ratio : float
        ``"slip"`` only: longitudinal slip ratio i; the track moves over the
        ground at (1 - i) r beta_dot. 0 is no slip.
    lateral_ratio : float
        ``"slip"`` only: lateral over longitudinal creep stiffness (> 0).
    """

    kind: str = "least-squares"
    slip_ratio: float = 0.0
    lateral_ratio: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in FORWARD_MODELS:
            raise ValueError(f"unknown forward model {self.kind!r} (known: {FORWARD_MODELS})")
        if not (np.isfinite(self.slip_ratio) and self.slip_ratio < 1.0):
            raise ValueError(f"slip_ratio must be finite and below 1, got {self.slip_ratio}")
        if not (np.isfinite(self.lateral_ratio) and self.lateral_ratio > 0.0):
            raise ValueError(f"lateral_ratio must be positive, got {self.lateral_ratio}")

    @property
    def code(self) -> int:
        """Kernel code: 0 least squares, 1 load-weighted, 2 slip."""
        return FORWARD_MODELS.index(self.kind)


@dataclass(frozen=True, eq=False)
class InputProfile:
    """Piecewise-linear inputs in time (held constant outside ``time``).

    Attributes
    ----------
    time : ndarray, shape (k,), s, increasing
    alpha_rate : ndarray, shape (k, 4), rad/s
        Leg joint rates at each time.
    sprocket : str
        ``"given"`` (``sprocket_rate`` is used) or ``"coordinated"`` (the
        simulator computes the sprocket rates from the state, the joint rates
        and ``forward_speed``).
    sprocket_rate : ndarray, shape (k, 4), rad/s
        Given sprocket rates (zeros when coordinated).
    forward_speed : ndarray, shape (k,), m/s
        Wanted vx for coordinated sprocket rates (zeros when given).
    yaw_rate : ndarray, shape (k,), rad/s
        The operator's wanted yaw rate (coordinated only; zeros when absent):
        closed-loop runs (``control``, ``sil``) skid-steer to it; the open-loop
        ``simulate`` drives straight.
    """

    time: np.ndarray
    alpha_rate: np.ndarray
    sprocket: str
    sprocket_rate: np.ndarray
    forward_speed: np.ndarray
    yaw_rate: np.ndarray | None = None

    def yaw_rate_at(self, t: float) -> float:
        """Wanted yaw rate at ``t``, rad/s (zero when the profile has none)."""
        if self.yaw_rate is None:
            return 0.0
        return float(np.interp(t, self.time, self.yaw_rate))

    def alpha_rate_at(self, t: float) -> np.ndarray:
        """Commanded joint rates at time ``t``, rad/s, shape (4,)."""
        return np.array([np.interp(t, self.time, self.alpha_rate[:, i]) for i in range(4)])

    def sprocket_rate_at(self, t: float) -> np.ndarray:
        """Given sprocket rates at time ``t``, rad/s, shape (4,)."""
        return np.array([np.interp(t, self.time, self.sprocket_rate[:, i]) for i in range(4)])

    def forward_speed_at(self, t: float) -> float:
        """Wanted forward speed at ``t``, m/s."""
        return float(np.interp(t, self.time, self.forward_speed))


@dataclass(frozen=True, eq=False)
class Scenario:
    """One run: the machine, where it starts, the ground and the inputs.

    Attributes
    ----------
    name : str
    machine : Machine
    duration : float, s
    dt : float, s
        Output and integration step.
    initial_alpha : ndarray, shape (4,), rad
    initial_rpy : ndarray, shape (3,), rad
    initial_xy : ndarray, shape (2,), m, in {A}
        The height of {B} is chosen so that the crawlers rest on the terrain.
    initial_outrigger : ndarray, shape (4,), m
    terrain : Terrain
    inputs : InputProfile
    soil : Soil
        The ground's soil (``[terrain] soil``; default rigid); the MuJoCo
        plant's track contact uses it (:mod:`quadcrawler.soil`).
    settle : bool
        Whether the initial pose is settled so that all four crawlers rest on
        the terrain (smallest change of attitude, then of leg angles); if not,
        only the height is chosen.
    correction : str
        Position-level contact correction after each step:
        ``"pose_and_legs"`` (default), ``"pose"`` or ``"none"``
        (see :mod:`quadcrawler.contact`).
    forward_model : ForwardModel
        The forward solution the kinematic simulator uses (default the
        paper's least squares; see :mod:`quadcrawler.slip`).
    control : dict
        The raw ``[control]`` table (closed-loop settings), validated by
        :func:`quadcrawler.control.control_config` when a control run uses it.
    source : str
        File it was read from.
    """

    name: str
    machine: Machine
    duration: float
    dt: float
    initial_alpha: np.ndarray
    initial_rpy: np.ndarray
    initial_xy: np.ndarray
    initial_outrigger: np.ndarray
    terrain: Terrain
    inputs: InputProfile
    soil: Soil = RIGID
    settle: bool = True
    correction: str = "pose_and_legs"
    forward_model: ForwardModel = field(default_factory=ForwardModel)
    control: dict[str, Any] = field(default_factory=dict)
    source: str = "<dict>"

    @property
    def n_steps(self) -> int:
        """Number of integration steps (the CSV has one row more)."""
        return int(round(self.duration / self.dt))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario file (docs/conventions.md section 4).

    Parameters
    ----------
    name_or_path : str or Path
        A shipped scenario name (``"pitch"``, ``"roll"``, ``"heave"``,
        ``"drive"``) or the path of a TOML file. The scenario's ``machine``
        is a shipped name or a path relative to the scenario file.

    Raises
    ------
    InputError
        Naming the file, the key and the value of the first problem found.
    """
    path = resolve(name_or_path, "scenario")
    return scenario_from_dict(read_toml(path), file=path)


def scenario_from_dict(data: dict[str, Any], *, file: str | Path = "<dict>") -> Scenario:
    """Validate a parsed scenario table; see :func:`load_scenario`."""
    top = Table(data, file)
    top.check_known(_TOP_KEYS)
    folder = Path(file).parent if str(file) != "<dict>" else None
    name = top.string("name", Path(str(file)).stem if str(file) != "<dict>" else "scenario")
    if top.has("description"):
        top.string("description")
    machine_ref = top.string("machine", "default")
    # Find the file first, then read it: "not found" is this file's key 'machine',
    # anything wrong inside the machine file is reported against that file.
    try:
        machine_path = resolve(machine_ref, "machine", relative_to=folder)
    except InputError as exc:
        raise top.error("machine", exc.message, machine_ref) from None
    machine = load_machine(machine_path)
    duration = top.number("duration", positive=True)
    dt = top.number("dt", 0.001, positive=True)
    if dt > duration:
        raise top.error("dt", f"must not exceed duration {duration:g} s", dt)
    n = duration / dt
    if not math.isfinite(n) or n > MAX_STEPS:
        raise top.error("dt", f"gives more than {MAX_STEPS} steps for duration {duration:g} s", dt)
    if abs(n - round(n)) > 1e-6 * max(n, 1.0):
        raise top.error("dt", f"must divide duration {duration:g} s into whole steps", dt)

    ini = top.table("initial", required=True)
    ini.check_known(_INITIAL_KEYS)
    alpha = np.radians(ini.vector("alpha_deg", 4))
    for i in range(4):
        lo, hi = machine.legs[i].alpha_limits
        if not lo <= alpha[i] <= hi:
            raise ini.error(
                f"alpha_deg[{i}]",
                f"outside leg {i + 1}'s alpha_limits_deg "
                f"[{math.degrees(lo):g}, {math.degrees(hi):g}] of machine '{machine.name}'",
                float(math.degrees(alpha[i])),
            )
    rpy = np.radians(ini.vector("rpy_deg", 3, [0.0, 0.0, 0.0], low=-180.0, high=180.0))
    if abs(rpy[1]) >= math.radians(89.0):
        raise ini.error("rpy_deg[1]", "pitch must lie within (-89, 89) deg", math.degrees(rpy[1]))
    position = ini.vector("position", (2, 3), [0.0, 0.0], low=-MAX_POSITION, high=MAX_POSITION)
    outrigger = ini.vector("outrigger", 4, machine.outriggers.tolist(), nonnegative=True)
    for i in range(4):
        lo, hi = machine.legs[i].outrigger_limits
        if not lo <= outrigger[i] <= hi:
            raise ini.error(
                f"outrigger[{i}]", f"outside leg {i + 1}'s outrigger_limits [{lo:g}, {hi:g}]",
                float(outrigger[i]),
            )

    settle = ini.raw("settle", True)
    if not isinstance(settle, bool):
        raise ini.error("settle", "expected true or false", settle)
    terrain = terrain_from_table(top.table("terrain"), folder)
    soil = soil_from_terrain_table(top.table("terrain"))
    inputs = _read_inputs(top.table("inputs", required=True))
    contact = top.table("contact")
    contact.check_known(_CONTACT_KEYS)
    correction = contact.string("correction", "pose_and_legs", choices=_CORRECTIONS)
    model = top.table("model")
    model.check_known(_MODEL_KEYS)
    forward_model = ForwardModel(
        model.string("forward", "least-squares", choices=FORWARD_MODELS),
        model.number("slip_ratio", 0.0, low=-1.0, high=0.95),
        model.number("lateral_ratio", 1.0, positive=True, high=1e6),
    )
    return Scenario(
        name=name,
        machine=machine,
        duration=duration,
        dt=dt,
        initial_alpha=alpha,
        initial_rpy=rpy,
        initial_xy=position[:2].copy(),
        initial_outrigger=outrigger,
        terrain=terrain,
        soil=soil,
        inputs=inputs,
        settle=settle,
        correction=correction,
        forward_model=forward_model,
        control=dict(top.table("control").data),
        source=str(file),
    )


def _read_inputs(t: Table) -> InputProfile:
    t.check_known(_INPUT_KEYS)
    time = t.vector("time", None)
    if np.any(np.diff(time) <= 0.0):
        raise t.error("time", "must be strictly increasing", time.tolist())
    k = time.size
    alpha_rate = np.radians(t.matrix("alpha_rate_deg_s", 4, low=-MAX_JOINT_RATE_DEG_S,
                                     high=MAX_JOINT_RATE_DEG_S))
    if alpha_rate.shape[0] != k:
        raise t.error("alpha_rate_deg_s", f"expected {k} rows (one per time)",
                      int(alpha_rate.shape[0]))
    if t.has("sprocket_rate"):
        if t.has("sprocket") or t.has("forward_speed") or t.has("yaw_rate_deg_s"):
            raise t.error("sprocket_rate", "give either sprocket_rate or sprocket = "
                          "\"coordinated\" with forward_speed, not both")
        rate = t.matrix("sprocket_rate", 4, low=-MAX_SPROCKET_RATE, high=MAX_SPROCKET_RATE)
        if rate.shape[0] != k:
            raise t.error("sprocket_rate", f"expected {k} rows (one per time)", int(rate.shape[0]))
        return InputProfile(time, alpha_rate, "given", rate, np.zeros(k))
    if not t.has("sprocket"):
        raise t.error("sprocket", 'missing: give sprocket_rate, or sprocket = "coordinated"')
    mode = t.string("sprocket", choices=("coordinated",))
    speed = (t.vector("forward_speed", k, low=-MAX_FORWARD_SPEED, high=MAX_FORWARD_SPEED)
             if t.has("forward_speed") else np.zeros(k))
    yaw = (np.radians(t.vector("yaw_rate_deg_s", k, low=-MAX_YAW_RATE_DEG_S,
                               high=MAX_YAW_RATE_DEG_S))
           if t.has("yaw_rate_deg_s") else np.zeros(k))
    return InputProfile(time, alpha_rate, mode, np.zeros((k, 4)), speed, yaw)
