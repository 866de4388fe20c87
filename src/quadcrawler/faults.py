"""Faults of the crawler machine: what they are, how they are injected, how they are detected.

Six faults (a sweep file's ``[faults.NAME]`` tables, ``docs/sweeps.md``):

==================  =============================================================
kind                injected (both engines unless said)
==================  =============================================================
``stuck_cylinder``  from ``t_start`` the leg's cylinder stops following its valve:
                    its joint rate is 0 (stroke frozen), its flow 0
``pressure_loss``   from ``t_start`` the cylinder leaks under load: the joint
                    creeps downward (alpha decreases, the platform corner sinks) at
                    ``sag_rate`` on top of what the valve delivers
``imu_bias``        from ``t_start`` the roll/pitch measurement gets a bias step
                    ``bias`` and extra white noise of std ``noise`` (own seeded rng)
``sensor_dropout``  from ``t_start`` for ``duration`` a sensor (``imu``: roll and
                    pitch; ``height``; ``alpha`` of a leg) holds its last value
                    (``mode = "hold"``) or reads NaN (``"missing"``)
``hole``            a pit (``diameter``, ``depth``, flat bottom, smooth rim) is dug
                    into the ground the machine drives on, but not into the map the
                    controller knows: the crawler of ``leg`` loses support over it
``track_stopped``   from ``t_start`` the leg's sprocket turns at 0 whatever the
                    command (kinematic: the forward model with that rate; MuJoCo:
                    that track's surface speed 0)
==================  =============================================================

Detection (:class:`FaultMonitor`) uses only what the controller measures --
the (faulty) attitude and height readings, the hip angle sensors, the contact
gaps, the platform pose from odometry, its own commands and its maps -- never
the injected faults:

- **cylinder tracking**: a model of the valves and cylinders
  (:class:`~quadcrawler.hydraulics.CylinderBank`, fed with the commands) predicts
  each joint's motion; over a sliding window a joint that the model says moved
  but that stood still is a *stuck cylinder*, one that drifted down against
  the model a *pressure loss*;
- **attitude consistency**: the attitude and height implied by the measured leg
  angles resting on the mapped terrain (a contact projection,
  :func:`~quadcrawler.contact.project_to_contact`) against the IMU: a lasting
  disagreement is an *IMU bias*;
- **staleness**: a reading that repeats bit for bit while the geometry says the
  machine moved, or that is missing (NaN), is a *sensor dropout*; a fresh value
  again is a recovery;
- **contact**: a crawler whose contact gap stays above :data:`LOST_CONTACT_GAP_M`
  has *lost contact* (a hole);
- **track slip**: the platform velocity measured by odometry against the one the
  forward model (paper eq. 7) predicts from the measured joint rates and the
  commanded sprocket rates; a lasting residual that one hypothesis "track j
  stands still" explains is a *stopped track* on leg j.

Each detection is a :class:`FaultEvent`; the controller reacts through a
:class:`~quadcrawler.controller.Degradation`: a fault stop (speed ramped to zero,
attitude levelled, as the interlock does) for cylinder, contact and track
faults, a stuck cylinder excluded from the posture tasks (its rate held at
zero), and a bad attitude or height sensor replaced by the geometry estimate.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ._validate import Table

__all__ = [
    "DETECTED_AS",
    "FAULT_KINDS",
    "Fault",
    "FaultEvent",
    "FaultInjector",
    "FaultMonitor",
    "Hole",
    "ImuBias",
    "PressureLoss",
    "SensorDropout",
    "StuckCylinder",
    "TrackStopped",
    "check_fault_for_scenario",
    "contact_static_margin",
    "fault_from_dict",
    "fault_from_table",
    "fault_outcome",
    "terrain_with_hole",
]

# --------------------------------------------------------------------------- thresholds

TRACKING_WINDOW_S = 1.0
"""Sliding window of the cylinder-tracking residual, s. Long enough to average the
valve model's small discretisation error, short enough to catch a leak of
0.5 deg/s within about a second."""

STUCK_MIN_MOTION_RAD = math.radians(0.3)
"""The valve model must predict at least this much joint travel over the window
(rad) before a still joint may be called stuck: below it the command is too small
to tell a stuck cylinder from one holding position."""

STUCK_STILL_FRACTION = 0.1
"""A joint that moved less than this fraction of the predicted travel is stuck."""

LEAK_DRIFT_RAD = math.radians(0.2)
"""Downward drift of a joint against the valve model over the window (rad) that
is called a pressure loss: detects sag rates above about 0.2 deg/s. The fault-free
course leaves a residual under 0.01 deg over the window (kinematic engine)."""

LEAK_PERSIST_S = 0.2
"""How long the leak condition must hold, s. On the MuJoCo plant the hip servo
(the oil column's stiffness) deflects with the load, so a joint moves against the
valve model by up to 0.16-0.19 deg over the window in the fault-free course
(kinematic engine: under 0.01 deg); a transient deflection crosses
:data:`LEAK_DRIFT_RAD` only briefly, a leak keeps growing."""

ATTITUDE_FILTER_HZ = 1.0
"""Corner of the first-order low-pass on the IMU-minus-geometry attitude, Hz
(averages IMU noise of 0.1 deg to about 0.02 deg)."""

BIAS_THRESHOLD_RAD = math.radians(0.5)
"""Filtered IMU-minus-geometry disagreement (roll or pitch, rad) called a bias.
The fault-free kinematic runs stay under 0.01 deg; contact compliance on the
MuJoCo plant is a few tenths of a degree."""

BIAS_PERSIST_S = 0.5
"""How long the disagreement must last, s."""

CONTACT_GAP_M = 0.03
"""The geometry estimate assumes four crawlers down: it is trusted only while
every contact gap is under this, m."""

STALE_SAMPLES = 10
"""Bit-identical consecutive readings (0.1 s at 100 Hz) before a sensor may be
called stale."""

STALE_MOTION_RAD = math.radians(0.02)
"""... and only if the geometry attitude moved more than this meanwhile (rad): a
machine standing still legitimately reads the same attitude."""

STALE_MOTION_M = 0.002
"""The same for the height reading, m."""

LOST_CONTACT_GAP_M = 0.03
"""Contact gap (m) above which a crawler has lost its support. The warp feedback
keeps the gaps of the fault-free course under 1 mm."""

WARP_GAP_M = 0.01
"""Spread of the four contact gaps (max - min, m) above which the crawlers no
longer rest on the mapped ground as a rigid machine can: the geometry estimate
and the forward model are then not trusted (fault-free course: under 1 mm).
A leg at its extension limit whose gap is still this far above the mean gap
cannot reach the ground (lost support; the kinematic engine's least-squares
contact spreads a hole over the four gaps, so a lone gap seldom reaches
:data:`LOST_CONTACT_GAP_M` there)."""

LOST_CONTACT_PERSIST_S = 0.1
"""How long the gap must stay above :data:`LOST_CONTACT_GAP_M`, s."""

TRACK_SPEED_RESIDUAL = 0.03
"""Horizontal speed residual (m/s) between odometry and the forward model that
calls for a track check: 10 % of the course speed."""

TRACK_YAW_RESIDUAL = math.radians(1.0)
"""Yaw-rate residual (rad/s) that calls for a track check."""

TRACK_PERSIST_S = 0.3
"""How long the residual must last, s."""

TRACK_FILTER_S = 0.25
"""The odometry-minus-model velocity residuals (of every hypothesis) are averaged
over this sliding window, s, before the thresholds. Odometry from pose
differences at 100 Hz carries the plant's contact vibration: on the MuJoCo
fault-free course a single step's residual reaches 1.3 to 2.9 times the
thresholds, the 0.25 s mean stays under 0.7 times them."""

TRACK_EXPLAINED_FRACTION = 0.25
"""The hypothesis "track j stands still" must leave at most this fraction of the
no-fault residual for leg j to be named."""

UPRIGHT_ATTITUDE_DEG = 20.0
"""A run counts as upright only if |roll| and |pitch| stayed under this, deg (the
default crawler itself rolls onto its edge at 33.7 deg; docs/stability.md)."""

MODEL_SUBSTEPS = 5
"""Substeps per control period of the monitor's valve model (2 ms at 100 Hz)."""

FAULT_KINDS = ("stuck_cylinder", "pressure_loss", "imu_bias", "sensor_dropout", "hole",
               "track_stopped")
"""The kinds of fault a sweep file may describe."""

DETECTED_AS = {
    "stuck_cylinder": "stuck_cylinder",
    "pressure_loss": "pressure_loss",
    "imu_bias": "imu_bias",
    "sensor_dropout": "sensor_dropout",
    "hole": "lost_contact",
    "track_stopped": "track_stopped",
}
"""The :class:`FaultEvent` kind that diagnoses each fault kind."""

_STOP_KINDS = frozenset({"stuck_cylinder", "pressure_loss", "lost_contact", "track_stopped"})
"""Detections that call for a fault stop (an unexplained ``track_slip`` is reported only:
steep ground the map lacks gives it too)."""


# --------------------------------------------------------------------------- the faults


@dataclass(frozen=True)
class StuckCylinder:
    """The cylinder of ``leg`` (1..4) stops following its valve from ``t_start`` (s)."""

    name: str
    leg: int
    t_start: float
    duration: float | None = None
    kind: str = "stuck_cylinder"


@dataclass(frozen=True)
class PressureLoss:
    """The cylinder of ``leg`` leaks from ``t_start``: the joint sags at ``sag_rate`` (rad/s)."""

    name: str
    leg: int
    t_start: float
    sag_rate: float
    duration: float | None = None
    kind: str = "pressure_loss"


@dataclass(frozen=True)
class ImuBias:
    """From ``t_start`` the attitude reading is off by ``bias`` (rad: roll, pitch, yaw)
    plus white noise of std ``noise`` (rad), drawn from ``default_rng(seed)``."""

    name: str
    bias: tuple[float, float, float]
    noise: float = 0.0
    seed: int = 0
    t_start: float = 0.0
    duration: float | None = None
    kind: str = "imu_bias"


@dataclass(frozen=True)
class SensorDropout:
    """``sensor`` (``imu``, ``height`` or ``alpha`` of ``leg``) holds its last value
    (``mode = "hold"``) or reads NaN (``"missing"``) over [t_start, t_start + duration)."""

    name: str
    sensor: str
    t_start: float
    duration: float
    leg: int | None = None
    mode: str = "hold"
    kind: str = "sensor_dropout"


@dataclass(frozen=True)
class Hole:
    """A pit centred at world ``position`` (m, x y), ``diameter`` and ``depth`` (m), in the
    ground under the path of crawler ``leg`` (not in the controller's map)."""

    name: str
    leg: int
    position: tuple[float, float]
    diameter: float
    depth: float
    t_start: float = 0.0
    duration: float | None = None
    kind: str = "hole"


@dataclass(frozen=True)
class TrackStopped:
    """The sprocket of ``leg`` stands still from ``t_start`` whatever the command."""

    name: str
    leg: int
    t_start: float
    duration: float | None = None
    kind: str = "track_stopped"


Fault = StuckCylinder | PressureLoss | ImuBias | SensorDropout | Hole | TrackStopped
"""Any one fault."""


def _active(fault: Fault, t: float) -> bool:
    end = math.inf if fault.duration is None else fault.t_start + fault.duration
    return fault.t_start <= t < end


_KEYS = {
    "stuck_cylinder": {"leg", "t_start", "duration"},
    "pressure_loss": {"leg", "t_start", "sag_rate_deg_s", "duration"},
    "imu_bias": {"bias_deg", "noise_deg", "seed", "t_start", "duration"},
    "sensor_dropout": {"sensor", "leg", "t_start", "duration", "mode"},
    "hole": {"leg", "position", "diameter", "depth"},
    "track_stopped": {"leg", "t_start", "duration"},
}
_REQUIRED = {
    "stuck_cylinder": ("leg", "t_start"),
    "pressure_loss": ("leg", "t_start", "sag_rate_deg_s"),
    "imu_bias": ("bias_deg",),
    "sensor_dropout": ("sensor", "t_start", "duration"),
    "hole": ("leg", "position", "diameter", "depth"),
    "track_stopped": ("leg", "t_start"),
}


def fault_from_table(t: Table, name: str) -> Fault:
    """One ``[faults.NAME]`` table, validated (keys named ``faults.NAME.key`` in errors).

    Raises
    ------
    InputError
        Unknown kind or key, a missing key, a leg outside 1..4, a negative
        time, a bad vector.
    """
    kind = t.string("kind", choices=FAULT_KINDS)
    t.check_known(frozenset(_KEYS[kind] | {"kind"}))

    def leg() -> int:
        v = t.raw("leg")
        if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 4:
            raise t.error("leg", "expected a leg number 1..4", v)
        return int(v)

    if t.has("leg") and not (kind == "sensor_dropout" and t.raw("sensor", None) != "alpha"):
        leg()
    for key in _REQUIRED[kind]:
        t.raw(key)

    def time(key: str, default: float | None) -> float | None:
        if not t.has(key):
            return default
        return t.number(key, nonnegative=True, high=1e6)

    t0 = time("t_start", 0.0)
    dur = time("duration", None)
    if dur is not None and dur == 0.0:
        raise t.error("duration", "must be positive", dur)
    if kind == "stuck_cylinder":
        return StuckCylinder(name, leg(), t0, dur)
    if kind == "pressure_loss":
        rate = t.number("sag_rate_deg_s", positive=True, high=30.0)
        return PressureLoss(name, leg(), t0, math.radians(rate), dur)
    if kind == "imu_bias":
        b = t.vector("bias_deg", 3)
        if np.any(np.abs(b) > 10.0):
            raise t.error("bias_deg", "each component must lie within [-10, 10] deg",
                          b.tolist())
        noise = t.number("noise_deg", 0.0, nonnegative=True, high=10.0)
        seed = t.raw("seed", 0)
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**63:
            raise t.error("seed", "expected a non-negative integer", seed)
        return ImuBias(name, tuple(float(math.radians(x)) for x in b), math.radians(noise),
                       int(seed), t0, dur)
    if kind == "sensor_dropout":
        sensor = t.string("sensor", choices=("imu", "height", "alpha"))
        mode = t.string("mode", "hold", choices=("hold", "missing"))
        if sensor == "alpha":
            lg = leg()
        else:
            if t.has("leg"):
                raise t.error("leg", f"sensor '{sensor}' belongs to no leg (only \"alpha\" "
                              "takes a leg)", t.raw("leg"))
            lg = None
        return SensorDropout(name, sensor, t0, float(dur), lg, mode)
    if kind == "hole":
        pos = t.vector("position", 2)
        diameter = t.number("diameter", positive=True, high=100.0)
        depth = t.number("depth", positive=True, high=10.0)
        return Hole(name, leg(), (float(pos[0]), float(pos[1])), diameter, depth)
    return TrackStopped(name, leg(), t0, dur)


def check_fault_for_scenario(fault: Fault, scenario: Any, where: Table) -> None:
    """Refuse a fault the scenario cannot carry (a hole off its terrain map)."""
    if isinstance(fault, Hole):
        try:
            terrain_with_hole(scenario.terrain, fault)
        except ValueError as exc:
            raise where.error("position", str(exc), list(fault.position)) from None


# --------------------------------------------------------------------------- the hole


def _pit_depth(d: np.ndarray, radius: float, depth: float) -> np.ndarray:
    """Depth of the pit at distance ``d`` (m) from its centre: flat bottom out to 70 % of
    the radius, then a smooth (cubic) rim up to the ground at the radius."""
    inner = 0.7 * radius
    u = np.clip((d - inner) / max(radius - inner, 1e-9), 0.0, 1.0)
    return depth * (1.0 - u * u * (3.0 - 2.0 * u))


def terrain_with_hole(terrain: Any, hole: Hole) -> Any:
    """The terrain with the pit dug in: a :class:`~quadcrawler.terrain.HeightmapTerrain`.

    Heightmap (and rough) terrains get the pit carved into their grid; flat
    ground becomes a 0.1 m grid around the pit (exact, since a height map is
    held at its edges). Other kinds are refused.

    Raises
    ------
    ValueError
        Another terrain kind, or a pit not inside the grid.
    """
    from .terrain import FlatTerrain, HeightmapTerrain

    r = 0.5 * hole.diameter
    cx, cy = hole.position
    if isinstance(terrain, FlatTerrain):
        cell = 0.1
        n = int(math.ceil((r + 1.0) / cell))
        heights = np.full((2 * n + 1, 2 * n + 1), terrain.height_m)
        base = HeightmapTerrain(heights, cell, (cx - n * cell, cy - n * cell))
    elif isinstance(terrain, HeightmapTerrain):
        base = terrain
    else:
        raise ValueError(f"a hole needs flat, heightmap or rough terrain, not "
                         f"'{getattr(terrain, 'kind', type(terrain).__name__)}'")
    x0, x1, y0, y1 = base.extent
    if not (x0 + r <= cx <= x1 - r and y0 + r <= cy <= y1 - r):
        raise ValueError(f"the hole (radius {r:g} m) must lie inside the terrain grid "
                         f"x [{x0:g}, {x1:g}], y [{y0:g}, {y1:g}] m")
    ny, nx = base.heights.shape
    X = base.origin[0] + np.arange(nx) * base.cell
    Y = base.origin[1] + np.arange(ny) * base.cell
    D = np.hypot(X[None, :] - cx, Y[:, None] - cy)
    z = np.array(base.heights, dtype=float) - _pit_depth(D, r, hole.depth)
    return HeightmapTerrain(z, base.cell, base.origin, kind=base.kind)


# --------------------------------------------------------------------------- injection


class FaultInjector:
    """Applies faults to a closed-loop run (mutable: held readings, the noise rng).

    Parameters
    ----------
    faults : sequence of Fault
    """

    def __init__(self, faults: tuple[Fault, ...] | list[Fault]) -> None:
        self.faults = tuple(faults)
        self._held: dict[str, Any] = {}
        self._rngs = {f.name: np.random.default_rng(f.seed) for f in self.faults
                      if isinstance(f, ImuBias)}

    def plant_terrain(self, terrain: Any) -> Any:
        """The ground the plant drives on (the controller keeps its map)."""
        for f in self.faults:
            if isinstance(f, Hole):
                terrain = terrain_with_hole(terrain, f)
        return terrain

    def joint_rates(self, t: float, alpha_rate: np.ndarray, flow: np.ndarray | None = None
                    ) -> np.ndarray:
        """Joint rates (rad/s, (4,)) the cylinders really give at ``t``; ``flow`` is
        zeroed in place for a stuck cylinder."""
        out = alpha_rate
        for f in self.faults:
            if isinstance(f, StuckCylinder | PressureLoss) and _active(f, t):
                out = np.array(out, dtype=float)
                i = f.leg - 1
                if isinstance(f, StuckCylinder):
                    out[i] = 0.0
                    if flow is not None:
                        flow[i] = 0.0
                else:
                    out[i] -= f.sag_rate
        return out

    def sprocket_rates(self, t: float, sprocket_rate: np.ndarray) -> np.ndarray:
        """Sprocket rates (rad/s, (4,)) the tracks really turn at, at ``t``."""
        out = sprocket_rate
        for f in self.faults:
            if isinstance(f, TrackStopped) and _active(f, t):
                out = np.array(out, dtype=float)
                out[f.leg - 1] = 0.0
        return out

    def measurement(self, meas: Any) -> Any:
        """The :class:`~quadcrawler.controller.Measurement` the faulty sensors give."""
        from .state import State

        t = meas.t
        roll, pitch, height = meas.roll, meas.pitch, meas.height
        alpha = meas.state.alpha
        for f in self.faults:
            if isinstance(f, ImuBias) and _active(f, t):
                e = self._rngs[f.name].standard_normal(2) if f.noise else np.zeros(2)
                roll += f.bias[0] + f.noise * float(e[0])
                pitch += f.bias[1] + f.noise * float(e[1])
        for f in self.faults:
            if not isinstance(f, SensorDropout):
                continue
            key = f.name
            if _active(f, t):
                if f.mode == "missing":
                    if f.sensor == "imu":
                        roll, pitch = math.nan, math.nan
                    elif f.sensor == "height":
                        height = math.nan
                    else:
                        alpha = np.array(alpha, dtype=float)
                        alpha[f.leg - 1] = math.nan
                    continue
                held = self._held.get(key)
                if f.sensor == "imu":
                    if held is None:
                        held = self._held[key] = (roll, pitch)
                    roll, pitch = held
                elif f.sensor == "height":
                    if held is None:
                        held = self._held[key] = height
                    height = held
                else:
                    i = f.leg - 1
                    if held is None:
                        held = self._held[key] = float(alpha[i])
                    alpha = np.array(alpha, dtype=float)
                    alpha[i] = held
            else:
                self._held.pop(key, None)
            # the last good value is what a hold repeats: remember it each step before
        st = meas.state
        if alpha is not st.alpha:
            st = State(st.position_a, st.R_ab, alpha, st.beta, st.outrigger)
        return replace(meas, roll=roll, pitch=pitch, height=height, state=st)


# --------------------------------------------------------------------------- detection


@dataclass(frozen=True)
class FaultEvent:
    """A fault the monitor detected (or a sensor that recovered).

    Attributes
    ----------
    t : float, s
    kind : str
        ``stuck_cylinder``, ``pressure_loss``, ``imu_bias``, ``sensor_dropout``,
        ``sensor_recovered``, ``lost_contact``, ``track_stopped`` or ``track_slip``
        (slip no single stopped track explains).
    leg : int or None
        1..4 where the fault belongs to a leg.
    evidence : dict
        The numbers that crossed their thresholds (SI units, or ``_deg`` keys).
    """

    t: float
    kind: str
    leg: int | None
    evidence: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"t_s": self.t, "kind": self.kind, "leg": self.leg, "evidence": self.evidence}


class _Persist:
    """Counts consecutive steps a condition holds."""

    def __init__(self, steps: int) -> None:
        self.need = max(1, steps)
        self.count = 0

    def update(self, cond: bool) -> bool:
        self.count = self.count + 1 if cond else 0
        return self.count >= self.need


class FaultMonitor:
    """Fault detectors on the controller's measurements and commands (see the module doc).

    Parameters
    ----------
    machine : Machine
    terrain : Terrain
        The controller's map (without any unmapped hole).
    controller : Controller
        For its no-slip rows (the forward model) and its rate.

    Attributes
    ----------
    events : list of FaultEvent
    """

    def __init__(self, machine: Any, terrain: Any, controller: Any) -> None:
        from .hydraulics import CylinderBank
        from .machine import machine_hydraulics

        self.m = machine
        self.terrain = terrain
        self.ctrl = controller
        self.period = controller.settings.period
        self.hyd = machine_hydraulics(machine)
        self.bank = CylinderBank(self.hyd, (machine.alpha_lower, machine.alpha_upper),
                                 self.period / MODEL_SUBSTEPS)
        n_win = max(1, int(round(TRACKING_WINDOW_S / self.period)))
        self._win: deque = deque(maxlen=n_win)
        self._bias_p = _Persist(int(round(BIAS_PERSIST_S / self.period)))
        self._gap_p = [_Persist(int(round(LOST_CONTACT_PERSIST_S / self.period)))
                       for _ in range(4)]
        self._track_p = _Persist(int(round(TRACK_PERSIST_S / self.period)))
        self._leak_p = [_Persist(int(round(LEAK_PERSIST_S / self.period))) for _ in range(4)]
        self._track_win: deque = deque(maxlen=max(1, int(round(TRACK_FILTER_S / self.period))))
        self._k_att = 1.0 - math.exp(-2.0 * math.pi * ATTITUDE_FILTER_HZ * self.period)
        self.events: list[FaultEvent] = []
        self._flagged: set[tuple[str, int | None]] = set()
        self._prev: Any = None
        self._geo: Any = None
        self._diff = np.zeros(2)
        self._diff_init = False
        self._stale: dict[str, dict[str, Any]] = {}
        self.stop = False
        self.frozen = np.zeros(4, dtype=bool)
        self._cylinder_flagged = np.zeros(4, dtype=bool)
        from .hydraulics import alpha_of_length

        s = controller.settings  # the joint angle at the extension keep-out band
        self._alpha_full = alpha_of_length(self.hyd, self.hyd.length_max - s.stroke_margin)
        self.bad_imu = False
        self.bad_height = False

    # -- helpers ----------------------------------------------------------------

    def _report(self, t: float, kind: str, leg: int | None, **evidence: Any) -> None:
        key = (kind, leg)
        if key in self._flagged:
            return
        self._flagged.add(key)
        self.events.append(FaultEvent(float(t), kind, leg, {k: float(v) if isinstance(
            v, float | np.floating) else v for k, v in evidence.items()}))
        if kind in _STOP_KINDS:
            self.stop = True
        if kind == "stuck_cylinder" and leg is not None:
            self.frozen[leg - 1] = True

    def _geometry(self, meas: Any) -> tuple[float, float, float, Any]:
        """Roll, pitch (rad) and height (m) the measured legs give resting on the map."""
        from .contact import project_to_contact
        from .controller import _roll_pitch
        from .state import State

        st = meas.state
        yaw = math.atan2(st.R_ab[1, 0], st.R_ab[0, 0])
        if self._geo is None:
            R0 = _rz(yaw)
            z0 = st.position_a[2]
        else:  # warm start: the last estimate, turned to the current heading
            r, p = _roll_pitch(self._geo.R_ab)
            R0 = _rpy(r, p, yaw)
            z0 = self._geo.position_a[2]
        alpha = np.where(np.isfinite(st.alpha), st.alpha,
                         self._geo.alpha if self._geo is not None else st.alpha)
        guess = State(np.array([st.position_a[0], st.position_a[1], z0]), R0, alpha,
                      st.beta, st.outrigger)
        geo, _ = project_to_contact(self.m, guess, self.terrain, "pose", 3)
        self._geo = geo
        roll, pitch = _roll_pitch(geo.R_ab)
        h = float(geo.position_a[2] - self.terrain.height(geo.position_a[:2]))
        return roll, pitch, h, geo

    # -- one step -----------------------------------------------------------------

    def update(self, meas: Any, alpha_rate_cmd: np.ndarray, sprocket_rate_cmd: np.ndarray
               ) -> Any:
        """Check one step; return the measurement the controller should use.

        Parameters
        ----------
        meas : Measurement
            This step's (possibly faulty) reading.
        alpha_rate_cmd, sprocket_rate_cmd : ndarray, shape (4,), rad/s
            The commands sent at the previous step (zero at the first).
        """
        t = meas.t
        st = meas.state
        alpha = np.asarray(st.alpha, dtype=float)
        gaps = np.asarray(meas.gaps, dtype=float)
        g_roll, g_pitch, g_h, geo = self._geometry(meas)
        all_down = bool(np.all(np.abs(gaps) < CONTACT_GAP_M)
                        and np.ptp(gaps) < WARP_GAP_M)

        # staleness and missing readings
        self._check_stale(t, "imu", None, (meas.roll, meas.pitch), (g_roll, g_pitch),
                          STALE_MOTION_RAD)
        self._check_stale(t, "height", None, (meas.height,), (g_h,), STALE_MOTION_M)
        imu_fresh = "imu" not in self._stale or not self._stale["imu"]["bad"]
        h_fresh = "height" not in self._stale or not self._stale["height"]["bad"]

        # attitude consistency (IMU bias)
        if imu_fresh and all_down and math.isfinite(meas.roll) and math.isfinite(meas.pitch):
            d = np.array([_wrap(meas.roll - g_roll), _wrap(meas.pitch - g_pitch)])
            if not self._diff_init:
                self._diff, self._diff_init = d, True
            else:
                self._diff = self._diff + self._k_att * (d - self._diff)
            if self._bias_p.update(bool(np.max(np.abs(self._diff)) > BIAS_THRESHOLD_RAD)):
                self.bad_imu = True
                self._report(t, "imu_bias", None, roll_diff_deg=math.degrees(self._diff[0]),
                             pitch_diff_deg=math.degrees(self._diff[1]))
        else:
            self._bias_p.update(False)

        # cylinder tracking against the valve model
        if self._prev is not None:
            a0 = self._prev["alpha"]
            a_model = a0.copy()
            for _ in range(MODEL_SUBSTEPS):
                ar = self.bank.step(a_model, alpha_rate_cmd)
                a_model = np.clip(a_model + ar * self.bank.dt, self.m.alpha_lower,
                                  self.m.alpha_upper)
            d_meas = alpha - a0
            d_model = a_model - a0
            ok = np.isfinite(d_meas)
            self._win.append((np.where(ok, d_meas, 0.0), np.where(ok, d_model, 0.0)))
            if len(self._win) == self._win.maxlen:
                dm = np.array([w[0] for w in self._win])
                dp = np.array([w[1] for w in self._win])
                moved = np.sum(np.abs(dm), axis=0)
                predicted = np.sum(np.abs(dp), axis=0)
                drift = np.sum(dm - dp, axis=0)
                net = np.sum(dm, axis=0)
                for i in range(4):
                    if self._cylinder_flagged[i]:
                        continue  # one diagnosis per cylinder
                    if predicted[i] > STUCK_MIN_MOTION_RAD and \
                            moved[i] < STUCK_STILL_FRACTION * predicted[i]:
                        self._cylinder_flagged[i] = True
                        self._report(t, "stuck_cylinder", i + 1,
                                     predicted_travel_deg=math.degrees(predicted[i]),
                                     measured_travel_deg=math.degrees(moved[i]))
                    elif self._leak_p[i].update(bool(drift[i] < -LEAK_DRIFT_RAD
                                                     and net[i] < -0.5 * LEAK_DRIFT_RAD)):
                        # the joint itself went down, further than the valves moved it
                        self._cylinder_flagged[i] = True
                        self._report(t, "pressure_loss", i + 1,
                                     drift_deg=math.degrees(drift[i]),
                                     net_travel_deg=math.degrees(net[i]),
                                     window_s=TRACKING_WINDOW_S)
            # track slip: odometry against the forward model (on mapped ground only)
            if np.ptp(gaps) < WARP_GAP_M:
                self._check_tracks(t, st, self._prev, alpha, sprocket_rate_cmd)
            else:
                self._track_p.update(False)
                self._track_win.clear()
        else:
            self.bank.reset()

        # lost contact: a gap too large, or a leg fully extended that still hangs
        ext_limit = np.minimum(self.m.alpha_upper, self._alpha_full) - math.radians(0.5)
        for i in range(4):
            hanging = gaps[i] > LOST_CONTACT_GAP_M or (
                alpha[i] >= ext_limit[i] and gaps[i] - float(np.mean(gaps)) > WARP_GAP_M)
            if self._gap_p[i].update(bool(hanging)):
                self._report(t, "lost_contact", i + 1, gap_m=float(gaps[i]),
                             gap_above_mean_m=float(gaps[i] - np.mean(gaps)),
                             alpha_deg=math.degrees(float(alpha[i])))

        self._prev = {"alpha": np.where(np.isfinite(alpha), alpha, geo.alpha),
                      "p": st.position_a.copy(), "R": st.R_ab.copy(), "state": st}
        # the reading the controller uses: a bad sensor replaced by the geometry estimate
        roll, pitch, height = meas.roll, meas.pitch, meas.height
        if self.bad_imu or not imu_fresh or not (math.isfinite(roll) and math.isfinite(pitch)):
            roll, pitch = g_roll, g_pitch
        if self.bad_height or not h_fresh or not math.isfinite(height):
            height = g_h
        if np.all(np.isfinite(alpha)):
            return replace(meas, roll=roll, pitch=pitch, height=height)
        from .state import State

        st2 = State(st.position_a, st.R_ab, np.where(np.isfinite(alpha), alpha, geo.alpha),
                    st.beta, st.outrigger)
        return replace(meas, roll=roll, pitch=pitch, height=height, state=st2)

    def _check_stale(self, t: float, sensor: str, leg: int | None, value: tuple,
                     reference: tuple, motion: float) -> None:
        s = self._stale.setdefault(sensor, {"last": None, "count": 0, "ref0": None,
                                            "bad": False})
        v = tuple(float(x) for x in value)
        if not all(math.isfinite(x) for x in v):
            if not s["bad"]:
                s["bad"] = True
                self._report_dropout(t, sensor, leg, "missing", 0.0)
            s["last"], s["count"] = None, 0
            return
        if s["last"] is not None and v == s["last"]:
            s["count"] += 1
            moved = max(abs(a - b) for a, b in zip(reference, s["ref0"], strict=True))
            if not s["bad"] and s["count"] >= STALE_SAMPLES and moved > motion:
                s["bad"] = True
                self._report_dropout(t, sensor, leg, "frozen", s["count"] * self.period,
                                     moved)
            return
        if s["bad"]:
            s["bad"] = False
            self.events.append(FaultEvent(float(t), "sensor_recovered", leg,
                                          {"sensor": sensor}))
            self._flagged.discard(("sensor_dropout", leg))
        s["last"], s["count"], s["ref0"] = v, 0, tuple(float(x) for x in reference)

    def _report_dropout(self, t: float, sensor: str, leg: int | None, how: str,
                        stale_s: float, moved: float = 0.0) -> None:
        key = ("sensor_dropout", leg)
        self._flagged.discard(key)
        self._report(t, "sensor_dropout", leg, sensor=sensor, reading=how,
                     stale_s=float(stale_s), reference_moved=float(moved))

    def _check_tracks(self, t: float, st: Any, prev: Any, alpha: np.ndarray,
                      sprocket_rate_cmd: np.ndarray) -> None:
        h = self.period
        R0, p0 = prev["R"], prev["p"]
        v_meas = (st.position_a - p0)[:2] / h
        yaw_meas = _wrap(_yaw(st.R_ab) - _yaw(R0)) / h
        ar = np.where(np.isfinite(alpha), alpha - prev["alpha"], 0.0) / h
        A, _ = self.ctrl._rows(prev["state"])
        L = A[:, :, :6].reshape(12, 6)
        LtL = L.T @ L
        rhs0 = -np.einsum("ijk,k->ij", A[:, :, 6:], ar).reshape(12)
        radii = self.m.sprocket_radii

        def residual(br: np.ndarray) -> np.ndarray:
            rhs = rhs0.copy()
            rhs[0::3] += radii * br
            tw = np.linalg.solve(LtL, L.T @ rhs)
            v_pred = (R0 @ tw[:3])[:2]
            w_pred = float((R0 @ tw[3:])[2])
            return np.array([v_meas[0] - v_pred[0], v_meas[1] - v_pred[1], yaw_meas - w_pred])

        rows = [residual(np.asarray(sprocket_rate_cmd, dtype=float))]
        for j in range(4):
            br = np.array(sprocket_rate_cmd, dtype=float)
            br[j] = 0.0
            rows.append(residual(br))
        self._track_win.append(np.array(rows))
        mean = np.mean(np.array(self._track_win), axis=0)  # (5, 3): filtered residuals
        e = np.maximum(np.hypot(mean[:, 0], mean[:, 1]) / TRACK_SPEED_RESIDUAL,
                       np.abs(mean[:, 2]) / TRACK_YAW_RESIDUAL)
        e0 = float(e[0])
        if not self._track_p.update(e0 > 1.0):
            return
        hyp = [float(x) for x in e[1:]]
        j = int(np.argmin(hyp))
        if hyp[j] <= TRACK_EXPLAINED_FRACTION * e0:
            self._report(t, "track_stopped", j + 1, residual=e0, explained_residual=hyp[j])
        else:
            self._report(t, "track_slip", None, residual=e0, best_hypothesis_leg=j + 1,
                         best_residual=hyp[j])


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    from .rotations import rpy_to_matrix

    return rpy_to_matrix(np.array([roll, pitch, yaw]))


def _yaw(R: np.ndarray) -> float:
    return math.atan2(float(R[1, 0]), float(R[0, 0]))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# --------------------------------------------------------------------------- outcome


def contact_static_margin(machine: Any, state: Any, terrain: Any,
                          gap_tol: float = LOST_CONTACT_GAP_M) -> float:
    """Static margin (m) over the crawlers actually on the ground (gap <= ``gap_tol``).

    :func:`quadcrawler.stability.stability_margins` takes all four crawlers as
    supporting; over a hole that overstates the margin. Here the support
    polygon is the convex hull (horizontal projection) of the patch corners of
    the crawlers in contact; the margin is the signed distance of the CoG's
    projection to it (positive inside). Fewer than two crawlers down: -inf.
    """
    from scipy.spatial import ConvexHull

    from .stability import mass_model, support_polygon

    poly = support_polygon(machine, state, terrain)
    down = poly.contact_gaps_m <= gap_tol
    if int(np.count_nonzero(down)) < 2:
        return -math.inf
    pts = poly.patch_corners_a[down].reshape(-1, 3)[:, :2]
    hull = ConvexHull(pts)
    c = mass_model(machine, state).cog_a[:2]
    # hull.equations: n . x + d <= 0 inside, n unit
    dist = -(hull.equations[:, :2] @ c + hull.equations[:, 2])
    if np.all(dist >= 0.0):
        return float(np.min(dist))
    v = pts[hull.vertices]
    w = np.roll(v, -1, axis=0)
    best = math.inf
    for a, b in zip(v, w, strict=True):
        ab = b - a
        u = np.clip(float((c - a) @ ab) / max(float(ab @ ab), 1e-300), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(c - (a + u * ab))))
    return -best


def _onset(fault: Fault | None, run: Any, machine: Any) -> float | None:
    """When the fault first acts on the machine (s): t_start, or for a hole the first
    row at which the crawler's patch reaches the pit (its centre within the pit's
    radius plus half the crawler's length)."""
    if fault is None:
        return None
    if not isinstance(fault, Hole):
        return fault.t_start
    from .kinematics import sprocket_positions_world
    from .state import State

    tr = run.trajectory
    r = 0.5 * fault.diameter + 0.5 * float(machine.crawler_lengths[fault.leg - 1])
    for k in range(tr.t.size):
        st = State(tr.position_a[k], tr.R_ab[k], tr.alpha[k])
        s = sprocket_positions_world(machine, st)[fault.leg - 1]
        if math.hypot(s[0] - fault.position[0], s[1] - fault.position[1]) < r:
            return float(tr.t[k])
    return None


def fault_outcome(fault: Fault | None, run: Any, scenario: Any, plant_terrain: Any,
                  stride: int = 10) -> dict[str, Any]:
    """What the run says about the fault: upright, margin, detected, delay, false alarms.

    Parameters
    ----------
    fault : Fault or None
        The injected fault (None: the fault-free baseline).
    run : ControlRun
        With ``fault_events``.
    scenario : Scenario
    plant_terrain : Terrain
        The ground the machine drove on (with any hole).
    stride : int
        Rows between margin samples (the last row is always sampled).

    Returns
    -------
    dict
        ``fault``, ``fault_kind``, ``upright`` (minimum contact-aware static
        margin > 0 and |roll|, |pitch| < :data:`UPRIGHT_ATTITUDE_DEG`),
        ``margin_above_zero``, ``min_contact_margin_m``, ``max_abs_attitude_deg``,
        ``onset_s``, ``detected`` (an event of the kind that diagnoses the fault,
        on its leg where it has one, at or after its onset), ``detection_t_s``,
        ``detection_delay_s``, ``false_alarms`` (detections before the onset, or
        any in the fault-free run), ``secondary_detections`` (after the onset,
        of another kind or leg: consequences of the fault), ``fault_events``.
    """
    from .state import State

    tr = run.trajectory
    n = tr.t.size
    rows = sorted(set(range(0, n, max(1, stride))) | {n - 1})
    margins = []
    for k in rows:
        st = State(tr.position_a[k], tr.R_ab[k], tr.alpha[k],
                   outrigger=scenario.initial_outrigger)
        margins.append(contact_static_margin(scenario.machine, st, plant_terrain))
    kmin = int(np.argmin(margins))
    min_margin = float(margins[kmin])
    att = float(np.max(np.abs(np.degrees(tr.rpy[:, :2]))))
    margin_ok = bool(min_margin > 0.0)
    onset = _onset(fault, run, scenario.machine)
    want = DETECTED_AS[fault.kind] if fault is not None else None
    leg = getattr(fault, "leg", None) if fault is not None else None
    hit = None
    false_alarms = 0
    secondary = 0
    for e in run.fault_events:
        if e.kind == "sensor_recovered":
            continue
        after = onset is not None and e.t >= onset - 1e-9
        good = (want is not None and e.kind == want and (leg is None or e.leg in (None, leg))
                and after)
        if good and hit is None:
            hit = e
        elif not after:
            false_alarms += 1
        elif not good:
            secondary += 1
    return {
        "fault": getattr(fault, "name", "none") if fault is not None else "none",
        "fault_kind": fault.kind if fault is not None else "none",
        "upright": bool(margin_ok and att < UPRIGHT_ATTITUDE_DEG),
        "margin_above_zero": margin_ok,
        "min_contact_margin_m": min_margin,
        "min_contact_margin_t_s": float(tr.t[rows[kmin]]),
        "max_abs_attitude_deg": att,
        "onset_s": onset,
        "detected": hit is not None,
        "detection_t_s": None if hit is None else hit.t,
        "detection_delay_s": None if hit is None or onset is None else hit.t - onset,
        "false_alarms": false_alarms,
        "secondary_detections": secondary,
        "fault_events": [e.as_dict() for e in run.fault_events],
    }


def fault_from_dict(name: str, data: dict[str, Any], file: str = "<dict>") -> Fault:
    """:func:`fault_from_table` on a plain dict (errors keyed ``faults.NAME.key``)."""
    return fault_from_table(Table(data, file, f"faults.{name}"), name)

