"""Faults of the crawler machine: what they are, how they are injected, how they are detected.

Six faults (a sweep file's ``[faults.NAME]`` tables, ``docs/sweeps.md``):

==================  =============================================================
kind                injected (both engines unless said)
==================  =============================================================
``stuck_cylinder``  from ``t_start`` the leg's piston is jammed: on the pressure
                    model it stands whatever the force (the valve's flow builds
                    pressure against it; MuJoCo: the hip locked); on the flow
                    source its joint rate is 0, its flow 0
``pressure_loss``   from ``t_start`` the cylinder leaks under load: on the pressure
                    model an orifice cap to tank sized so that the leg sags at
                    ``sag_rate`` under the load it carries at the onset (faster
                    under more load); on the flow source the joint creeps down at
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

Physical faults of the pressure model (:mod:`quadcrawler.hydraulics.pressure`, which
every run uses unless ``[control] hydraulics = "flow"``; these four need it), set
in its parameter arrays from ``t_start``:

=======================  ========================================================
``hydraulic_leak``       an orifice from the leg's cap chamber to tank passing
                         ``leak_lpm`` at 100 bar: the flow grows with the
                         pressure, the leg sags faster the more it carries
``spool_stuck``          the leg's spool stays at ``position`` (0: closed, the
                         leg held; else open, the leg moving uncommanded)
``relief_stuck_open``    the leg's cap relief opens at tank pressure: the leg
                         cannot hold its load
``pump_pressure_loss``   the pump's cut-off falls to ``pressure_bar``: no leg can
                         push a load above it
=======================  ========================================================

Detection (:class:`~quadcrawler.control.faults.detection.FaultMonitor`) reads only what the machine
has -- the step's
sensor frames, the estimator's estimate and its own commands -- never the engine's
state, the terrain map or the injected faults (``detection.py`` says how each check
works: cylinder tracking and the oil balance from hip encoders, strokes and
pressures; the IMU's tilt against its gyro; frozen, missing and rejected sensors;
lost contact from crawler loads and the leg geometry; a stopped track from its
encoder, confirmed by the gyro's yaw rate).

Each detection is a :class:`~quadcrawler.control.faults.detection.FaultEvent`; the controller
reacts through a
:class:`~quadcrawler.control.controller.Degradation`: a fault stop (speed ramped to zero,
attitude levelled, as the interlock does) for cylinder, contact and track
faults, a stuck cylinder excluded from the posture tasks (its rate held at
zero); a bad IMU is reported only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..._validate import Table

__all__ = [
    "DETECTED_AS",
    "FAULT_KINDS",
    "HYDRAULIC_FAULTS",
    "Fault",
    "Hole",
    "HydraulicLeak",
    "ImuBias",
    "PressureLoss",
    "PumpPressureLoss",
    "ReliefStuckOpen",
    "SensorDropout",
    "SpoolStuck",
    "StuckCylinder",
    "TrackStopped",
    "fault_from_dict",
    "fault_from_table",
]

FAULT_KINDS = ("stuck_cylinder", "pressure_loss", "imu_bias", "sensor_dropout", "hole",
               "track_stopped", "hydraulic_leak", "spool_stuck", "relief_stuck_open",
               "pump_pressure_loss")
"""The kinds of fault a sweep file may describe."""

DETECTED_AS = {
    "stuck_cylinder": "stuck_cylinder",
    "pressure_loss": "pressure_loss",
    "imu_bias": "imu_bias",
    "sensor_dropout": "sensor_dropout",
    "hole": "lost_contact",
    "track_stopped": "track_stopped",
    "hydraulic_leak": "pressure_loss",
    "spool_stuck": "stuck_cylinder",
    "relief_stuck_open": "pressure_loss",
    "pump_pressure_loss": "stuck_cylinder",
}
"""The :class:`~quadcrawler.control.faults.detection.FaultEvent` kind that diagnoses each fault
kind."""

STOP_KINDS = frozenset({"stuck_cylinder", "pressure_loss", "lost_contact", "track_stopped"})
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


@dataclass(frozen=True)
class HydraulicLeak:
    """From ``t_start`` an orifice from ``leg``'s cap chamber to tank passing ``leak_flow``
    (m^3/s) at 100 bar (flow ~ sqrt of the pressure)."""

    name: str
    leg: int
    t_start: float
    leak_flow: float
    duration: float | None = None
    kind: str = "hydraulic_leak"


@dataclass(frozen=True)
class SpoolStuck:
    """From ``t_start`` ``leg``'s spool stays at ``position`` (fraction of stroke)."""

    name: str
    leg: int
    t_start: float
    position: float
    duration: float | None = None
    kind: str = "spool_stuck"


@dataclass(frozen=True)
class ReliefStuckOpen:
    """From ``t_start`` ``leg``'s cap relief opens at tank pressure."""

    name: str
    leg: int
    t_start: float
    duration: float | None = None
    kind: str = "relief_stuck_open"


@dataclass(frozen=True)
class PumpPressureLoss:
    """From ``t_start`` the pump's cut-off is ``pressure`` (Pa)."""

    name: str
    t_start: float
    pressure: float
    duration: float | None = None
    kind: str = "pump_pressure_loss"


HYDRAULIC_FAULTS = (HydraulicLeak, SpoolStuck, ReliefStuckOpen, PumpPressureLoss)
"""Faults that act on the pressure model (a run with any of them uses it)."""

Fault = (StuckCylinder | PressureLoss | ImuBias | SensorDropout | Hole | TrackStopped
         | HydraulicLeak | SpoolStuck | ReliefStuckOpen | PumpPressureLoss)
"""Any one fault."""


def fault_active(fault: Fault, t: float) -> bool:
    end = math.inf if fault.duration is None else fault.t_start + fault.duration
    return fault.t_start <= t < end


_KEYS = {
    "stuck_cylinder": {"leg", "t_start", "duration"},
    "pressure_loss": {"leg", "t_start", "sag_rate_deg_s", "duration"},
    "imu_bias": {"bias_deg", "noise_deg", "seed", "t_start", "duration"},
    "sensor_dropout": {"sensor", "leg", "t_start", "duration", "mode"},
    "hole": {"leg", "position", "diameter", "depth"},
    "track_stopped": {"leg", "t_start", "duration"},
    "hydraulic_leak": {"leg", "t_start", "leak_lpm", "duration"},
    "spool_stuck": {"leg", "t_start", "position", "duration"},
    "relief_stuck_open": {"leg", "t_start", "duration"},
    "pump_pressure_loss": {"t_start", "pressure_bar", "duration"},
}
_REQUIRED = {
    "stuck_cylinder": ("leg", "t_start"),
    "pressure_loss": ("leg", "t_start", "sag_rate_deg_s"),
    "imu_bias": ("bias_deg",),
    "sensor_dropout": ("sensor", "t_start", "duration"),
    "hole": ("leg", "position", "diameter", "depth"),
    "track_stopped": ("leg", "t_start"),
    "hydraulic_leak": ("leg", "t_start", "leak_lpm"),
    "spool_stuck": ("leg", "t_start", "position"),
    "relief_stuck_open": ("leg", "t_start"),
    "pump_pressure_loss": ("t_start", "pressure_bar"),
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
    if kind == "hydraulic_leak":
        q = t.number("leak_lpm", positive=True, high=1000.0)
        return HydraulicLeak(name, leg(), t0, q * 1e-3 / 60.0, dur)
    if kind == "spool_stuck":
        return SpoolStuck(name, leg(), t0, t.number("position", low=-1.0, high=1.0), dur)
    if kind == "relief_stuck_open":
        return ReliefStuckOpen(name, leg(), t0, dur)
    if kind == "pump_pressure_loss":
        p = t.number("pressure_bar", nonnegative=True, high=1000.0)
        return PumpPressureLoss(name, t0, p * 1e5, dur)
    return TrackStopped(name, leg(), t0, dur)


def fault_from_dict(name: str, data: dict[str, Any], file: str = "<dict>") -> Fault:
    """:func:`fault_from_table` on a plain dict (errors keyed ``faults.NAME.key``)."""
    return fault_from_table(Table(data, file, f"faults.{name}"), name)
