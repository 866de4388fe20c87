"""The machine description: an immutable, validated model of one crawler machine.

The machine is built and checked once (from a TOML file, docs/conventions.md section 3) into
a frozen :class:`Machine`; positions, angles and rates live in a separate
:class:`~quadcrawler.state.State`. Everything inside is in SI units (m, kg,
rad); degrees appear only in the file.

Leg order everywhere is 1 front-left, 2 front-right, 3 rear-left,
4 rear-right (index 0..3 in arrays).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._arrays import frozen
from ._files import read_toml, resolve
from ._validate import Table
from .constants import MAX_LENGTH, MAX_MASS, MIN_LENGTH, MIN_MASS
from .errors import InputError
from .hydraulics.system import HydraulicSystem, hydraulics_from_tables, hydraulics_of
from .sensor_spec import SensorSpec, sensor_spec_from_table

__all__ = [
    "LEG_NAMES", "Leg", "Machine", "load_machine", "machine_from_dict", "machine_hydraulics",
]

LEG_NAMES = ("front_left", "front_right", "rear_left", "rear_right")
"""Default leg names, in leg order."""

_SIDES = (1, -1, 1, -1)  # sigma_i: +1 left, -1 right (docs/conventions.md section 1)

_DEFAULT_CRAWLER_MASS = 600.0  # kg, per crawler, when the file gives none
_DEFAULT_LINK_MASS = 200.0  # kg, per leg link, when the file gives none

_TOP_KEYS = frozenset(
    {
        "name", "description", "platform", "crawler", "leg", "payload", "stability",
        "hydraulics", "sensors",
    }
)
_PAYLOAD_KEYS = frozenset({"mass", "position"})
_STABILITY_KEYS = frozenset({"margin_threshold"})
_DEFAULT_MARGIN_THRESHOLD = 0.3  # m, static stability margin below which the interlock acts
_PLATFORM_KEYS = frozenset({"mass", "size", "inertia"})
_CRAWLER_KEYS = frozenset({"sprocket_radius", "length", "width", "mass"})
_LEG_KEYS = frozenset(
    {
        "name",
        "hip",
        "link_length",
        "direction",
        "alpha_limits_deg",
        "outrigger",
        "outrigger_limits",
        "link_mass",
        "cylinder",
    }
) | _CRAWLER_KEYS


_LENGTH = {"low": MIN_LENGTH, "high": MAX_LENGTH}  # m, a machine dimension
_COORD = {"low": -MAX_LENGTH, "high": MAX_LENGTH}  # m, a coordinate in {B}
_MASS = {"low": MIN_MASS, "high": MAX_MASS}  # kg, a machine part




@dataclass(frozen=True, eq=False)
class Leg:
    """One leg with its crawler.

    Attributes
    ----------
    name : str
        Leg name (``"front_left"``, ...).
    hip_b : ndarray, shape (3,), m, in {B}
        Hip joint position h_i.
    link_length : float, m
        l_i, hip joint to sprocket centre.
    direction : int
        d_i: +1 for a leg pointing forward, -1 for one pointing backward.
    side : int
        sigma_i: +1 for a left leg, -1 for a right leg.
    alpha_limits : tuple of float, rad
        (lower, upper) joint-angle limits, alpha measured downward from the
        horizontal in the leg's pointing direction.
    outrigger : float, m
        Default outrigger extension e_i (lateral, outward).
    outrigger_limits : tuple of float, m
        (lower, upper) outrigger extension limits.
    sprocket_radius : float, m
        r_i.
    crawler_length, crawler_width : float, m
        Track contact patch size.
    crawler_mass, link_mass : float, kg
        Masses of the crawler and the leg link.
    """

    name: str
    hip_b: np.ndarray
    link_length: float
    direction: int
    side: int
    alpha_limits: tuple[float, float]
    outrigger: float
    outrigger_limits: tuple[float, float]
    sprocket_radius: float
    crawler_length: float
    crawler_width: float
    crawler_mass: float
    link_mass: float


@dataclass(frozen=True, eq=False)
class Machine:
    """An immutable crawler machine (the model; the state lives elsewhere).

    Attributes
    ----------
    name : str
        Machine name.
    platform_mass : float, kg
        Mass of the upper body; {B} has its origin at its centre of gravity.
    platform_size : ndarray, shape (3,), m
        Length, width, height of the platform box.
    platform_inertia_b : ndarray, shape (3, 3), kg m^2, in {B}
        Platform inertia about its centre of gravity.
    legs : tuple of Leg
        The four legs in leg order.
    payload_mass : float, kg
        Optional payload carried by the platform (0 for none).
    payload_position_b : ndarray, shape (3,), m, in {B}
        Where the payload's centre of gravity sits.
    margin_threshold : float, m
        Static stability margin below which the stability interlock acts.
    hydraulics : HydraulicSystem or None
        The leg cylinders, pump and valves (:mod:`quadcrawler.hydraulics.system`):
        the file's ``[hydraulics]`` and ``[leg.cylinder]`` tables, the
        shipped defaults where absent. None for a machine built in memory
        without them, or whose file has none and whose joint limits the
        defaults don't fit (:func:`machine_hydraulics` then gives the
        defaults or says why not).
    sensors : SensorSpec
        The file's ``[sensors]`` table (:mod:`quadcrawler.sensor_spec`), the
        defaults where absent.
    source : str
        File the machine was read from (``"<dict>"`` if built in memory).

    Notes
    -----
    The per-leg arrays (``hips_b``, ``link_lengths``, ...) stack the leg
    values in leg order for the vectorised kernels; they are read-only.
    """

    name: str
    platform_mass: float
    platform_size: np.ndarray
    platform_inertia_b: np.ndarray
    legs: tuple[Leg, Leg, Leg, Leg]
    payload_mass: float = 0.0
    payload_position_b: np.ndarray = field(default_factory=lambda: frozen([0.0, 0.0, 0.0]))
    margin_threshold: float = _DEFAULT_MARGIN_THRESHOLD
    hydraulics: HydraulicSystem | None = None
    sensors: SensorSpec = field(default_factory=SensorSpec)
    source: str = "<dict>"
    hips_b: np.ndarray = field(init=False, repr=False)
    link_lengths: np.ndarray = field(init=False, repr=False)
    directions: np.ndarray = field(init=False, repr=False)
    sides: np.ndarray = field(init=False, repr=False)
    outriggers: np.ndarray = field(init=False, repr=False)
    sprocket_radii: np.ndarray = field(init=False, repr=False)
    alpha_lower: np.ndarray = field(init=False, repr=False)
    alpha_upper: np.ndarray = field(init=False, repr=False)
    crawler_lengths: np.ndarray = field(init=False, repr=False)
    crawler_widths: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "hips_b", frozen([leg.hip_b for leg in self.legs]))
        put(self, "link_lengths", frozen([leg.link_length for leg in self.legs]))
        put(self, "directions", frozen([leg.direction for leg in self.legs]))
        put(self, "sides", frozen([leg.side for leg in self.legs]))
        put(self, "outriggers", frozen([leg.outrigger for leg in self.legs]))
        put(self, "sprocket_radii", frozen([leg.sprocket_radius for leg in self.legs]))
        put(self, "alpha_lower", frozen([leg.alpha_limits[0] for leg in self.legs]))
        put(self, "alpha_upper", frozen([leg.alpha_limits[1] for leg in self.legs]))
        put(self, "crawler_lengths", frozen([leg.crawler_length for leg in self.legs]))
        put(self, "crawler_widths", frozen([leg.crawler_width for leg in self.legs]))

    @property
    def total_mass(self) -> float:
        """Mass of the whole machine with its payload, kg."""
        legs = sum(leg.crawler_mass + leg.link_mass for leg in self.legs)
        return self.platform_mass + legs + self.payload_mass


def machine_hydraulics(machine: Machine) -> HydraulicSystem:
    """The machine's hydraulics, or the shipped defaults for its legs when it has none.

    (:func:`quadcrawler.hydraulics.system.hydraulics_of`, which builds the defaults.)

    Raises
    ------
    InputError
        When the machine has none and the defaults don't fit its joint limits
        (the linkage must lengthen monotonically over them): give a
        ``[hydraulics]`` table.
    """
    return hydraulics_of(machine)


def box_inertia(mass: float, size: np.ndarray) -> np.ndarray:
    """Inertia of a solid box about its centre, shape (3, 3), kg m^2."""
    a, b, c = size
    return np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) * (mass / 12.0)


def load_machine(name_or_path: str | Path, *, relative_to: Path | None = None) -> Machine:
    """Load and validate a machine file (docs/conventions.md section 3).

    Parameters
    ----------
    name_or_path : str or Path
        A shipped machine name (``"default"``) or the path of a TOML file.
    relative_to : Path, optional
        Folder against which a relative path is tried first.

    Returns
    -------
    Machine

    Raises
    ------
    InputError
        On a missing file, malformed TOML or any invalid value; the message
        names the file, the key and the value.
    """
    path = resolve(name_or_path, "machine", relative_to=relative_to)
    return machine_from_dict(read_toml(path), file=path)


def machine_from_dict(data: dict[str, Any], *, file: str | Path = "<dict>") -> Machine:
    """Validate a parsed machine table and build the :class:`Machine`.

    See :func:`load_machine`; ``file`` is used only in messages.
    """
    top = Table(data, file)
    top.check_known(_TOP_KEYS)
    name = top.string("name", "machine")
    if top.has("description"):
        top.string("description")

    plat = top.table("platform", required=True)
    plat.check_known(_PLATFORM_KEYS)
    mass = plat.number("mass", positive=True, low=MIN_MASS, high=MAX_MASS)
    size = plat.vector("size", 3, positive=True, **_LENGTH)
    if plat.has("inertia"):
        inertia = _read_inertia(plat)
    else:
        inertia = box_inertia(mass, size)
    if not np.all(np.isfinite(inertia)):
        raise plat.error("mass", "gives a non-finite platform inertia with this size", mass)

    crawler = top.table("crawler")
    crawler.check_known(_CRAWLER_KEYS)
    crawler_defaults = {
        "sprocket_radius": crawler.number("sprocket_radius", 0.3, positive=True, **_LENGTH),
        "length": crawler.number("length", 1.2, positive=True, **_LENGTH),
        "width": crawler.number("width", 0.4, positive=True, **_LENGTH),
        "mass": crawler.number("mass", _DEFAULT_CRAWLER_MASS, positive=True, **_MASS),
    }

    raw_legs = top.raw("leg")
    if not isinstance(raw_legs, list) or not all(isinstance(x, dict) for x in raw_legs):
        raise top.error("leg", "expected an array of [[leg]] tables", raw_legs)
    if len(raw_legs) != 4:
        raise top.error("leg", "expected exactly four [[leg]] tables", len(raw_legs))
    leg_tables = [Table(raw, file, f"leg[{i + 1}]") for i, raw in enumerate(raw_legs)]
    legs = tuple(
        _read_leg(t, i, crawler_defaults) for i, t in enumerate(leg_tables)
    )
    _check_leg_order(legs, file)
    payload = top.table("payload")
    payload.check_known(_PAYLOAD_KEYS)
    payload_mass = payload.number("mass", 0.0, nonnegative=True, high=MAX_MASS)
    payload_position = payload.vector("position", 3, [0.0, 0.0, 0.0], **_COORD)
    stab = top.table("stability")
    stab.check_known(_STABILITY_KEYS)
    threshold = stab.number("margin_threshold", _DEFAULT_MARGIN_THRESHOLD, nonnegative=True,
                            high=MAX_LENGTH)
    hyd_tables = [t.table("cylinder") for t in leg_tables]
    given = top.has("hydraulics") or any(t.data for t in hyd_tables)
    try:
        hydraulics: HydraulicSystem | None = hydraulics_from_tables(
            top.table("hydraulics"), hyd_tables,
            [leg.link_length for leg in legs], [leg.alpha_limits for leg in legs],
        )
    except InputError:
        if given:
            raise
        hydraulics = None  # no hydraulics in the file and the defaults don't fit its legs
    sensors = sensor_spec_from_table(top.table("sensors"))
    machine = Machine(
        name=name,
        platform_mass=mass,
        platform_size=frozen(size),
        platform_inertia_b=frozen(inertia),
        legs=legs,  # type: ignore[arg-type]
        payload_mass=payload_mass,
        payload_position_b=frozen(payload_position),
        margin_threshold=threshold,
        hydraulics=hydraulics,
        sensors=sensors,
        source=str(file),
    )
    if given and hydraulics is not None:  # a file without hydraulics is a kinematic machine
        _check_can_stand(machine, hyd_tables, file)
    return machine


def _check_can_stand(machine: Machine, leg_tables: list[Table], file: str | Path) -> None:
    """Refuse a machine a leg of which needs more than relief to stand on level ground."""
    from .hydraulics.statics import standing_problem

    problem = standing_problem(machine)
    if problem is None:
        return
    i, chamber, needed, relief, alpha = problem
    own = leg_tables[i].has("bore")
    raise InputError(
        f"the machine cannot stand: leg {i + 1} ({machine.legs[i].name}) needs "
        f"{needed / 1e5:.1f} bar {chamber} pressure at alpha {math.degrees(alpha):.1f} deg "
        f"on level ground, above the relief setting {relief / 1e5:.1f} bar "
        "(a larger bore or a higher relief_bar)",
        file=file, key=f"leg[{i + 1}].cylinder.bore" if own else "hydraulics.cylinder.bore",
        value=machine.hydraulics.cylinders[i].bore,
    )


def _read_inertia(plat: Table) -> np.ndarray:
    value = plat.raw("inertia")
    if isinstance(value, list) and len(value) == 3 and all(isinstance(r, list) for r in value):
        inertia = plat.matrix("inertia", 3)
        if not np.allclose(inertia, inertia.T):
            raise plat.error("inertia", "must be symmetric", value)
    else:
        inertia = np.diag(plat.vector("inertia", 3, positive=True))
    eig = np.linalg.eigvalsh(inertia)
    a, b, c = np.sort(eig)
    if a <= 0.0 or a + b < c * (1.0 - 1e-12):
        raise plat.error(
            "inertia", "must be positive definite and meet the triangle inequality", value
        )
    return inertia


def _read_leg(t: Table, index: int, crawler: dict[str, float]) -> Leg:
    t.check_known(_LEG_KEYS)
    name = t.string("name", LEG_NAMES[index])
    hip = t.vector("hip", 3, **_COORD)
    link_length = t.number("link_length", positive=True, **_LENGTH)
    direction = t.string("direction", choices=("forward", "backward"))
    lim = t.vector("alpha_limits_deg", 2)
    if not -180.0 <= lim[0] < lim[1] <= 180.0:
        raise t.error(
            "alpha_limits_deg", "must be ordered [lower, upper] within [-180, 180] deg",
            lim.tolist(),
        )
    e_lim = t.vector("outrigger_limits", 2, [0.0, 0.0], nonnegative=True, high=MAX_LENGTH)
    if e_lim[0] > e_lim[1]:
        raise t.error("outrigger_limits", "must be ordered [lower, upper]", e_lim.tolist())
    e = t.number("outrigger", float(e_lim[0]), nonnegative=True)
    if not e_lim[0] <= e <= e_lim[1]:
        raise t.error(
            "outrigger", f"must lie within outrigger_limits {e_lim.tolist()}", e
        )
    return Leg(
        name=name,
        hip_b=frozen(hip),
        link_length=link_length,
        direction=1 if direction == "forward" else -1,
        side=_SIDES[index],
        alpha_limits=(math.radians(lim[0]), math.radians(lim[1])),
        outrigger=e,
        outrigger_limits=(float(e_lim[0]), float(e_lim[1])),
        sprocket_radius=t.number("sprocket_radius", crawler["sprocket_radius"], positive=True,
                                 **_LENGTH),
        crawler_length=t.number("length", crawler["length"], positive=True, **_LENGTH),
        crawler_width=t.number("width", crawler["width"], positive=True, **_LENGTH),
        crawler_mass=t.number("mass", crawler["mass"], positive=True, **_MASS),
        link_mass=t.number("link_mass", _DEFAULT_LINK_MASS, positive=True, **_MASS),
    )


def _check_leg_order(legs: tuple[Leg, ...], file: str | Path) -> None:
    """Legs must come as front-left, front-right, rear-left, rear-right."""
    checks = (
        (0, 1, 1, "leg 1 (front-left) must lie left of leg 2 (front-right): larger hip y"),
        (2, 3, 1, "leg 3 (rear-left) must lie left of leg 4 (rear-right): larger hip y"),
        (0, 2, 0, "leg 1 (front-left) must lie ahead of leg 3 (rear-left): larger hip x"),
        (1, 3, 0, "leg 2 (front-right) must lie ahead of leg 4 (rear-right): larger hip x"),
    )
    for a, b, axis, message in checks:
        if not legs[a].hip_b[axis] > legs[b].hip_b[axis]:
            raise InputError(
                message + " (legs are listed in leg order)",
                file=file,
                key=f"leg[{a + 1}].hip",
                value=legs[a].hip_b.tolist(),
            )
